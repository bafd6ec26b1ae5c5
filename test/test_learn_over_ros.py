"""Fine-tuning over ROS (policy_node learn:=true, nac_ros/learning/online.py): transitions assembled from
messages are the in-process loop's, and against the real lock-step sim_node (separate processes) the node
learns, checkpoints on Ctrl-C and resumes where it stopped."""
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from nac_ros.bags import schema
from nac_ros.learning.checkpoint import load_checkpoint
from rosgraph import ros_env, start_node, stop, wait_for


def make_run(out, online_steps=400, learning_starts=40, checkpoint_interval=0, **overrides):
    """A nac-train-like run folder (checkpoint.pt + policy.pt) of an untrained MLP state policy."""
    from dataclasses import replace

    from nac_ros.learning.config import track_state_config
    from nac_ros.learning.learner import Learner
    from sim.env import TrackEnv

    cfg = replace(track_state_config("nac"), pretrain_updates=0, online_steps=online_steps, batch_size=32,
                  learning_starts=learning_starts, checkpoint_interval=checkpoint_interval, progress=False,
                  tensorboard=False, num_envs=1, **overrides)
    env = TrackEnv(obs_mode="state")
    learner = Learner(cfg, env.observation_space, 9, out_dir=out)
    learner.save_checkpoint()
    learner.close()
    env.close()
    return out / "policy.pt"


def test_messages_make_the_in_process_transitions(tmp_path):
    """Driving an in-process env and feeding its messages (poses, step records, in either order) to the
    OnlineLearner stores exactly the env's transitions, and the updates follow the in-process credit."""
    from nac_ros.learning.online import open_online_learner
    from sim import actions
    from sim.env import TrackEnv

    src = make_run(tmp_path / "run", online_steps=120, learning_starts=20)
    logs = []
    online = open_online_learner(src, tmp_path / "ros", log=logs.append)
    env = TrackEnv(obs_mode="state", time_limit=30)
    online.set_track(env.track)
    expected, t_ns, steps = [], 0, 0

    def send_obs():
        x, y, yaw = env.world.pose()
        online.observe(t_ns, (x, y, yaw, env.car_velocity()[0]))

    episode = -1
    while steps < 120:
        episode += 1
        env.reset(seed=episode)
        send_obs()
        obs = env.state_observation()
        online.start_episode()
        done = False
        while not done and steps < 120:
            action = online.act(obs, t_ns)
            before, prev = t_ns, obs
            twist = actions.action_to_twist(action, env.speed_setpoint)
            _, reward, terminated, truncated, info = env.step_twist(twist.linear_x, twist.angular_z)
            t_ns += schema.CONTROL_PERIOD_NS
            rec = schema.step_record(episode=episode, step=env.steps - 1, obs_stamp_ns=before, next_obs_stamp_ns=t_ns,
                                     action=action, linear_x=twist.linear_x, angular_z=twist.angular_z, reward=reward,
                                     reward_kind="lane", info=info, terminated=terminated, truncated=truncated)
            obs = env.state_observation()
            if steps % 2:  # the record and the observation come on different topics, in either order
                online.record(rec)
                send_obs()
            else:
                send_obs()
                online.record(rec)
            expected.append((prev, action, reward, obs, terminated, truncated))
            steps += 1
            done = terminated or truncated
        t_ns += schema.CONTROL_PERIOD_NS
    assert online.wait_idle(60)
    learner = online.learner
    assert learner.env_steps == 120 and online.finished
    assert learner.updates == 120 - 20 + 1  # learning_starts 20, then one update per step (Learner._learn)
    got = learner.replay.all_transitions()
    assert len(got.action) == len(expected)
    np.testing.assert_allclose(got.obs.numpy(), np.stack([e[0] for e in expected]), atol=1e-5)
    np.testing.assert_allclose(got.next_obs.numpy(), np.stack([e[3] for e in expected]), atol=1e-5)
    assert got.action.tolist() == [e[1] for e in expected]
    np.testing.assert_allclose(got.reward.numpy(), [e[2] for e in expected], rtol=1e-6)
    assert got.terminated.tolist() == [float(e[4]) for e in expected]
    assert got.truncated.tolist() == [float(e[5]) for e in expected]
    assert np.all((got.behaviour_prob.numpy() > 0) & (got.behaviour_prob.numpy() <= 1))  # π_Q's own μ(a|s)
    online.close()
    env.close()
    state = load_checkpoint(tmp_path / "ros" / "checkpoint.pt")
    assert state["env_steps"] == 120 and state["updates"] == learner.updates
    assert any("budget of 120 environment steps reached" in line for line in logs)


def test_learn_steps_extends_a_resumed_run(tmp_path):
    """learn_steps counts from where the run stands, a resumed one included: a spent budget is refused
    with a hint, and learn_steps then gives that many steps more (in the checkpoint and config.json)."""
    from nac_ros.learning.checkpoint import save_checkpoint
    from nac_ros.learning.online import start_run

    src = make_run(tmp_path / "run")
    learner, started = start_run(src, tmp_path / "ros", 100)
    assert started.startswith("started from") and learner.cfg.online_steps == 100
    learner.close()
    state = load_checkpoint(tmp_path / "ros" / "checkpoint.pt")
    save_checkpoint(tmp_path / "ros" / "checkpoint.pt", dict(state, env_steps=100))  # as if it had learned 100 steps
    with pytest.raises(ValueError, match="budget is spent .*set learn_steps"):
        start_run(src, tmp_path / "ros", 0)
    learner, started = start_run(src, tmp_path / "ros", 50)
    assert started == "resumed" and learner.env_steps == 100 and learner.cfg.online_steps == 150
    learner.close()
    assert load_checkpoint(tmp_path / "ros" / "checkpoint.pt")["config"]["online_steps"] == 150
    assert json.loads((tmp_path / "ros" / "config.json").read_text())["online_steps"] == 150


def test_bad_learning_parameters_are_one_clear_line(tmp_path):
    src = make_run(tmp_path / "run")
    (tmp_path / "lonely").mkdir()
    (tmp_path / "lonely" / "policy.pt").write_bytes(src.read_bytes())
    cases = [
        (["learn:=true", f"checkpoint:={tmp_path / 'lonely' / 'policy.pt'}"], "no such file"),
        (["learn:=true", f"checkpoint:={src}", "learn_steps:=-1"], "learn_steps"),
        (["learn:=true", f"checkpoint:={src}", "max_update_lag:=0"], "max_update_lag"),
    ]
    for params, text in cases:
        out = subprocess.run([sys.executable, "-m", "nac_ros.nodes.policy_node", "--ros-args",
                              *[x for p in params for x in ("-p", p)]], env=ros_env(), capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 2, out.stderr
        errors = [line for line in out.stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and text in errors[0], out.stderr
    out = subprocess.run([sys.executable, "-m", "nac_ros.cli.loop", "drive", "--checkpoint",
                          str(tmp_path / "lonely" / "policy.pt"), "--learn"], env=ros_env(), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "--learn: no checkpoint.pt beside" in out.stderr, out.stderr


CHECKPOINT_LINE = re.compile(r"checkpoint: \S+ at env step (\d+), update (\d+)")
RESUMED_LINE = re.compile(r"learning: resumed into \S+ at env step (\d+), update (\d+)")


def test_learns_against_the_lockstep_sim_checkpoints_on_ctrl_c_and_resumes(tmp_path):
    src = make_run(tmp_path / "run", online_steps=5000, learning_starts=40, checkpoint_interval=60)
    learn_dir = tmp_path / "ros"
    env = ros_env()
    logs = {name: tmp_path / f"{name}.log" for name in ("sim", "learn1", "learn2")}
    sim = start_node("sim_node", "mode:=lockstep", "seed:=3", "time_limit:=40", env=env, log=logs["sim"])
    procs = [sim]

    def checkpoints(log):
        return [tuple(map(int, m)) for m in CHECKPOINT_LINE.findall(log.read_text(errors="replace"))] if log.exists() else []

    try:
        node = start_node("policy_node", f"checkpoint:={src}", "learn:=true", f"learn_dir:={learn_dir}", env=env,
                          log=logs["learn1"])
        procs.append(node)
        # a periodic checkpoint (every 60 steps, at an episode end) with updates made
        wait_for(lambda: any(u > 0 for _, u in checkpoints(logs["learn1"])), 240, "a checkpoint with updates")
        assert stop(node, timeout=60) == 0, logs["learn1"].read_text()
        # the line of the last checkpoint comes after /rosout is gone: said plainly, not rclpy's complaint
        assert "Failed to publish log message to rosout" not in logs["learn1"].read_text()
        steps, updates = checkpoints(logs["learn1"])[-1]  # the one written on Ctrl-C
        assert steps > 40 and updates == steps - 40 + 1, logs["learn1"].read_text()
        state = load_checkpoint(learn_dir / "checkpoint.pt")
        assert (state["env_steps"], state["updates"]) == (steps, updates)
        assert (learn_dir / state["replay_file"]).is_file() and (learn_dir / "policy.pt").is_file()

        node2 = start_node("policy_node", f"checkpoint:={src}", "learn:=true", f"learn_dir:={learn_dir}", env=env,
                           log=logs["learn2"])
        procs.append(node2)
        wait_for(lambda: RESUMED_LINE.search(logs["learn2"].read_text(errors="replace")) if logs["learn2"].exists()
                 else None, 120, "the resumed run")
        resumed = tuple(map(int, RESUMED_LINE.search(logs["learn2"].read_text()).groups()))
        assert resumed == (steps, updates)
        wait_for(lambda: any(s > steps for s, _ in checkpoints(logs["learn2"])), 240, "a checkpoint after the resume")
        assert stop(node2, timeout=60) == 0, logs["learn2"].read_text()
        steps2, updates2 = checkpoints(logs["learn2"])[-1]
        assert steps2 > steps and updates2 - updates == steps2 - steps  # one update per step, continued
    finally:
        for proc in reversed(procs):
            stop(proc)
    rows = (learn_dir / "metrics.csv").read_text().splitlines()
    returns = [r for r in rows if ",charts/episodic_return," in r]
    assert len(returns) >= 3, rows[-5:]


def test_nac_loop_drive_learn_records_a_bag_that_nac_train_reads(tmp_path):
    """nac-loop drive --learn --record: the node fine-tunes, Ctrl-C leaves its checkpoint and a closed bag
    whose episodes nac-train's reader takes (its experience, as transitions)."""
    import signal

    from nac_ros.bags.reader import read_bags
    from rosgraph import ROOT, wait_steps

    src = make_run(tmp_path / "run", online_steps=5000, learning_starts=20)
    bag, log, learn_dir = tmp_path / "bag", tmp_path / "loop.log", tmp_path / "learn"
    env = ros_env()
    loop = subprocess.Popen([sys.executable, "-m", "nac_ros.cli.loop", "drive", "--checkpoint", str(src), "--no-cockpit",
                             "--learn", "--learn-dir", str(learn_dir), "--record", str(bag)], cwd=ROOT, env=env,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: "the policy drives" in log.read_text(), 180, "nac-loop drive start")
        wait_steps(env, 60)
    finally:
        loop.send_signal(signal.SIGINT)
        rc = loop.wait(180)
    text = log.read_text()
    assert rc == 0 and "Traceback" not in text, text
    steps, updates = [tuple(map(int, m)) for m in CHECKPOINT_LINE.findall(text)][-1]
    assert steps >= 60 and updates == steps - 20 + 1, text
    data = read_bags([bag], obs="state")
    assert data.transitions >= steps - 5, (data.transitions, steps)  # the recorder saw what the learner stored


def test_a_lost_observation_or_a_late_start_begins_a_new_piece(tmp_path):
    """Records whose observation never comes are given up (the stream goes on in a new piece of the
    episode), a node that joins mid-episode starts its piece at the next observation."""
    from nac_ros.learning.online import MAX_WAITING_RECORDS, open_online_learner
    from sim.track import Track, TrackConfig

    src = make_run(tmp_path / "run", online_steps=1000, learning_starts=900)
    online = open_online_learner(src, tmp_path / "ros", log=lambda _: None)
    online.set_track(Track(TrackConfig(seed=0)))
    info = {"reward_terms": {}, "damage": 0.0}

    def rec(step, end=False):
        return schema.step_record(episode=0, step=step, obs_stamp_ns=step * 10, next_obs_stamp_ns=(step + 1) * 10,
                                  action=1, linear_x=0.5, angular_z=0.0, reward=1.0, reward_kind="lane", info=info,
                                  terminated=False, truncated=end)

    pose = (0.0, -2.0, 0.0, 0.5)
    online.observe(50, pose)  # joined at step 5: its first record starts a piece at the next observation
    for step in range(5, 10):
        online.observe((step + 1) * 10, pose)
        online.record(rec(step))
    assert online.wait_idle(30) and online.env_steps == 4  # steps 6..9 stored; step 5 only opened the piece
    online.record(rec(10))  # observation 110 is lost
    for step in range(11, 12 + MAX_WAITING_RECORDS):
        online.observe((step + 1) * 10, pose)
        online.record(rec(step))
    assert online.wait_idle(30)
    assert online.lost_records == 1
    assert online.env_steps == 4 + MAX_WAITING_RECORDS  # step 11 opened a new piece, the rest stored
    online.close()


def test_a_takeover_online_stores_the_action_it_replaced(tmp_path):
    """Coaching with learn:=true: a step the person drove (the record's actor) keeps what the policy
    wanted where it differs (takeover_replaced=lower learns from it); the policy's own steps keep none."""
    from nac_ros.learning.online import open_online_learner
    from sim.track import Track, TrackConfig

    src = make_run(tmp_path / "run", online_steps=1000, learning_starts=900)
    online = open_online_learner(src, tmp_path / "ros", log=lambda _: None)
    online.set_track(Track(TrackConfig(seed=0)))
    info = {"reward_terms": {}, "damage": 0.0}
    drivers = [("policy", 1), ("person", 7), ("person", 1), ("policy", 1)]  # (who, the policy's action)
    pose = (0.0, -2.0, 0.0, 0.5)
    online.observe(0, pose)
    for step, (who, wanted) in enumerate(drivers):
        online.observe((step + 1) * 10, pose)
        online.record(schema.step_record(episode=0, step=step, obs_stamp_ns=step * 10,
                                         next_obs_stamp_ns=(step + 1) * 10, action=1, linear_x=0.5, angular_z=0.0,
                                         reward=1.0, reward_kind="lane", info=info, terminated=False,
                                         truncated=False, actor={"actor": who, "policy_action": wanted}))
    assert online.wait_idle(30) and online.env_steps == 4
    assert online.learner.replay.all_transitions().replaced_action.tolist() == [-1, 7, -1, -1]
    online.close()
