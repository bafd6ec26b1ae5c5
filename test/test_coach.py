"""Coaching (nac-loop coach): the policy drives the real-time sim, a held key in the cockpit takes
over, and every step record says who acted and what the policy wanted."""
import json
import math
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest
import torch

from nac_ros.bags import schema
from nac_ros.bags.reader import read_bags
from nac_ros.bags.takeovers import coaching_summary, takeover_demonstrations
from nac_ros.nodes.cockpit.coach import ADVICE_TIMEOUT_S, Coach
from nac_ros.nodes.cockpit.driver import NEUTRAL, Driver
from rosgraph import ros_env, start_loop
from sim import actions
from test_cockpit import free_port, loop_url, open_page, stop_loop, wait_reply

LEFT_ACCELERATE = actions.action_index(0, 0)


def advice(action: int) -> dict:
    return schema.advice_record(1, action, 0.5, 0.1)


def test_coach_hands_the_car_over_and_back():
    coach, driver = Coach(grace_s=1.0), Driver()
    coach.on_advice(advice(3), now=0.0)
    assert coach.command(driver, 0.0) is None  # nobody drives before start
    coach.started = True
    assert coach.command(driver, 0.1)[:2] == ("policy", 3)
    driver.set_input(0, 0)
    coach.on_input(0, 0, now=0.2)  # a key: the person drives at once
    actor, action, twist, policy_action = coach.command(driver, 0.2)
    assert (actor, action, policy_action) == ("person", LEFT_ACCELERATE, 3)
    assert twist == actions.action_to_twist(LEFT_ACCELERATE, driver.base)
    coach.on_input(0, 1, now=0.3)  # another key while holding: the same takeover
    driver.set_input(*NEUTRAL)
    coach.on_input(*NEUTRAL, now=0.5)  # released: the person keeps the car for the grace time
    coach.on_advice(advice(4), now=1.0)
    assert coach.command(driver, 1.4)[:2] == ("person", actions.action_index(*NEUTRAL))
    assert coach.command(driver, 1.6)[:2] == ("policy", 4)
    assert coach.takeovers == 1
    coach.on_input(2, 1, now=2.0)
    assert coach.takeovers == 2 and coach.as_dict(2.0)["driver"] == "person"


def test_the_policy_does_not_drive_on_old_advice():
    coach, driver = Coach(started=True), Driver()
    coach.on_advice(advice(5), now=0.0)
    assert coach.command(driver, ADVICE_TIMEOUT_S / 2)[0] == "policy"
    assert coach.command(driver, ADVICE_TIMEOUT_S + 0.1) is None  # policy_node went quiet: the sim waits
    assert coach.as_dict(ADVICE_TIMEOUT_S + 0.1)["advice"] is None
    driver.base = 2.0
    coach.on_advice(advice(actions.action_index(1, 1)), now=5.0)
    assert coach.command(driver, 5.0)[2] == actions.action_to_twist(actions.action_index(1, 1), 2.0)  # on the sim's set-point


def test_coaching_messages_are_checked():
    record = schema.parse_actor_record(json.dumps(schema.actor_record("person", 2, None)))
    assert record == {"actor": "person", "action": 2, "policy_action": None}
    for bad, field in (({"actor": "robot", "action": 1}, "actor"), ({"actor": "person", "action": 9}, "action"),
                       ({"actor": "person", "action": 1, "policy_action": 1.5}, "policy_action"),
                       ({"actor": "person"}, "action")):
        with pytest.raises(schema.RecordError, match=field):
            schema.parse_actor_record(json.dumps(bad))
    assert schema.parse_advice_record(json.dumps(advice(8)))["action"] == 8
    with pytest.raises(schema.RecordError, match="prob"):
        schema.parse_advice_record(json.dumps({**advice(1), "prob": 2.0}))
    step = json.loads(json.dumps(schema.step_record(
        episode=0, step=0, obs_stamp_ns=0, next_obs_stamp_ns=1, action=2, linear_x=0.5, angular_z=0.0, reward=0.0,
        reward_kind="lane", info={"reward_terms": {}, "damage": 0.0}, terminated=False, truncated=False,
        actor=schema.actor_record("person", 2, 7))))
    assert schema.check_step_record(step)["actor"] == "person" and step["policy_action"] == 7
    with pytest.raises(schema.RecordError, match="actor"):
        schema.check_step_record({**step, "actor": 3})


@pytest.fixture(scope="module")
def forward_policy(tmp_path_factory):
    """An untrained state policy whose greedy action is straight + accelerate: it drives off at once
    (a policy that stands still waits with the real-time sim for someone to take over)."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import save_policy
    from sim.env import TrackEnv

    path = tmp_path_factory.mktemp("forward") / "policy.pt"
    env = TrackEnv(obs_mode="state")
    cfg = LearnerConfig(method="nac", network="mlp", frame_stack=1, progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9)
    with torch.no_grad():
        learner.q_net.body[-1].bias[actions.action_index(1, 0)] += 100.0
    save_policy(path, learner.q_net, learner.net_kwargs, cfg)
    env.close()
    return path


def step_records(bag) -> list[dict]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == "/episode/step"]
        return [schema.parse_step_record(reader.deserialize(raw, c.msgtype).data)
                for c, _, raw in reader.messages(connections=connections)]


def test_coach_in_the_browser_takeovers_are_recorded(browser, tmp_path, forward_policy):
    """As a user coaches: nac-loop coach, press start, hold ↑ to take over, let go, the policy drives
    again; the bag says who acted at each step."""
    bag, log = tmp_path / "coached", tmp_path / "coach.log"
    loop = start_loop(["coach", "--checkpoint", forward_policy, "--port", free_port(), "--record", bag],
                      log, ros_env())
    try:
        page, errors = open_page(browser, loop_url(log))
        page.wait_for_function("cockpit.state && cockpit.state.coach !== null", timeout=30_000)
        assert page.is_visible("#coach") and "press start" in page.inner_text("#coach-driver")
        steps = page.evaluate("cockpit.state.episode.steps")
        time.sleep(2.0)  # before start nobody drives: the real-time sim waits
        assert page.evaluate("cockpit.state.episode.steps") == steps
        page.click("#coach")
        assert wait_reply(page, "coach")["ok"]
        page.wait_for_function("cockpit.state.coach.advice !== null", timeout=60_000)  # policy_node advises
        page.keyboard.down("ArrowLeft")  # the person steers left and speeds up (the policy only speeds up)
        page.keyboard.down("ArrowUp")
        page.wait_for_function("cockpit.state.coach.driver === 'person' && cockpit.state.coach.person_steps >= 4",
                               timeout=60_000)
        assert page.inner_text("#coach-driver").startswith("you")
        page.keyboard.up("ArrowUp")
        page.keyboard.up("ArrowLeft")
        page.wait_for_function("cockpit.state.coach.driver === 'policy' && cockpit.state.coach.policy_steps >= 5",
                               timeout=60_000)
        assert page.evaluate("cockpit.state.coach.takeovers") == 1
        assert page.inner_text("#coach-counts").startswith("1 (")
        assert errors == [], errors
        page.close()
    finally:
        stop_loop(loop, log, ("recorder_node", "cockpit_node", "policy_node", "sim_node"))
    records = step_records(bag)
    actors = [r.get("actor") for r in records]
    assert "person" in actors and "policy" in actors, actors
    first_person = actors.index("person")
    assert "policy" in actors[first_person:], actors  # handed back
    person = [r for r in records if r.get("actor") == "person"]
    assert all(r["action"] in (LEFT_ACCELERATE, actions.action_index(0, 1), actions.action_index(1, 1)) for r in person)
    assert sum(r["action"] == LEFT_ACCELERATE for r in person) >= 3  # ← ↑ held, then released
    assert sum(r.get("policy_action") is not None for r in person) >= len(person) // 2  # what the policy wanted
    policy = [r for r in records if r.get("actor") == "policy"]
    assert policy and all(r["policy_action"] == r["action"] == actions.action_index(1, 0) for r in policy)
    assert not math.isnan(sum(r["reward"] for r in records))

    # nac-train reads the takeovers: every step a demonstration, or (--takeovers person) the person's only
    data = read_bags([bag], obs="state")
    person_read = int(sum(ep.takeovers.sum() for ep in data.episodes))
    assert 0 < person_read < data.transitions and coaching_summary(data).startswith(f"coached: the person drove {person_read} of")
    kept = takeover_demonstrations(data, "person")
    assert kept.transitions == person_read and all(len(ep) for ep in kept.episodes)
    replaced = [(int(r["policy_action"]), r["action"]) for r in person if r.get("policy_action") is not None
                and r["policy_action"] != r["action"]]
    read = np.concatenate([ep.replaced_actions for ep in kept.episodes])
    got, recorded = Counter(read[read >= 0].tolist()), Counter(a for a, _ in replaced)
    assert got and not got - recorded and got.total() >= recorded.total() - 1  # what they replaced (one step may
    # lack its next observation at the recording's end)
    train = subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(bag), "--obs", "state", "--takeovers",
                            "person", "--set", "takeover_replaced=lower", "--set", "log_interval=10", "--pretrain-steps",
                            "20", "--online-steps", "0", "--eval-episodes", "1", "--no-progress", "--out", str(tmp_path / "run")],
                           capture_output=True, text=True, timeout=600)
    assert train.returncode == 0, train.stderr[-3000:]
    assert f"the person drove {person_read} of" in train.stdout and "only the person's steps are" in train.stdout
    assert "takeover_loss" in (tmp_path / "run" / "metrics.csv").read_text()


@pytest.mark.slow  # seconds of simulated driving: the full suite
def test_the_scripted_coach_takes_over_before_a_crash_and_hands_back(tmp_path, forward_policy):
    """nac-demos --driver coach: the policy floors it; the person-like coach takes over before it hits
    something and hands back once the car is safe, and the bag says who drove each step."""
    bag = tmp_path / "coached"
    run = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--out", str(bag), "--driver", "coach",
                          "--checkpoint", str(forward_policy), "--transitions", "300", "--time-limit", "200",
                          "--no-progress"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    records = step_records(bag)
    actors = [r["actor"] for r in records]
    takeovers = handovers = 0
    for r, before in zip(records, [None, *records]):
        same = before is not None and before["episode"] == r["episode"]
        was = before["actor"] if same else "policy"  # each episode starts with the policy driving
        takeovers += (was, r["actor"]) == ("policy", "person")
        handovers += (was, r["actor"]) == ("person", "policy")
    assert takeovers >= 2 and handovers >= 2, actors
    assert f"coached: {takeovers} takeovers; the person drove {actors.count('person')} steps" in run.stdout, run.stdout
    # the policy never drives into what is ahead: it had the car in no crash
    crashes = [r for r in records if r.get("termination_reason") == "crash"]
    assert all(r["actor"] == "person" for r in crashes), crashes
    assert all(r["policy_action"] == actions.action_index(1, 0) for r in records)  # what it wanted, every step
    data = read_bags([bag], obs="state")
    assert coaching_summary(data).startswith(f"coached: the person drove {actors.count('person')} of {len(records)}")


def test_a_checkpoint_without_the_coach_driver_is_one_line(tmp_path, forward_policy):
    run = subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--out", str(tmp_path / "b"), "--checkpoint",
                          str(forward_policy)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "coach driver needs the checkpoint" in run.stderr and "Traceback" not in run.stderr
