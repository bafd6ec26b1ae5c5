"""policy_node drives the lock-step sim with a checkpoint from a short training (all real processes)."""
import json
import subprocess
import sys

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags.schema import stamp_ns
from rosgraph import log_has, ros_env, start_node, stop, wait_for, wait_sim_idle

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="module")
def pixel_policy(tmp_path_factory):
    """A Nature-CNN NAC policy pretrained briefly on an expert's pixel demonstrations."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.replay import ReplayBuffer
    from sim.demonstrator import ScriptedExpert
    from sim.env import TrackEnv

    out = tmp_path_factory.mktemp("policy")
    env = TrackEnv(obs_mode="pixels", time_limit=60)
    expert = ScriptedExpert(p=0.0, seed=0)
    demos = ReplayBuffer(capacity=200, obs_shape=(84, 84), obs_dtype=np.uint8, frame_stack=4)
    obs, _ = env.reset(seed=0)
    expert.reset(env, seed=0)
    demos.start_episode(obs)
    done = False
    while not done:
        a = expert.act(env)
        obs, r, terminated, truncated, _ = env.step(a)
        demos.add(a, r, obs, terminated, truncated)
        done = terminated or truncated
    env.close()
    cfg = LearnerConfig(method="nac", network="cnn", pretrain_updates=10, online_steps=0, batch_size=16,
                        target_update_interval=10, eval_interval=0, checkpoint_interval=0, progress=False,
                        tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9, out_dir=out)
    learner.fit(demos)
    learner.close()
    assert (out / "policy.pt").exists()
    return out / "policy.pt"


def test_policy_drives_lockstep_sim_and_its_actions_replay_exactly(tmp_path, pixel_policy):
    from nac_ros.learning.policy import Policy

    env = ros_env()
    bag = tmp_path / "bag"
    logs = {name: tmp_path / f"{name}.log" for name in ("rec", "sim", "policy")}
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=logs["rec"])
    procs = [rec]
    try:
        wait_for(lambda: log_has(logs["rec"], "recording"), 30, "recorder start")
        sim = start_node("sim_node", "mode:=lockstep", "seed:=1", "time_limit:=25", env=env, log=logs["sim"])
        procs.append(sim)
        wait_for(lambda: log_has(logs["rec"], "first message on /camera/image_raw"), 60, "first image in the recorder")
        policy = start_node("policy_node", f"checkpoint:={pixel_policy}", "wait_for_subscribers:=2", env=env,
                            log=logs["policy"])
        procs.append(policy)
        wait_for(lambda: log_has(logs["rec"], "first message on /cmd_vel"), 60, "the policy's first command")
        # conditions, not a sleep: two episodes over (time_limit 25) and at least 45 steps seen
        watch = subprocess.run([sys.executable, "-c", WATCH_STEPS, "45"], env=env, capture_output=True, text=True,
                               timeout=300)
        assert int(watch.stdout) >= 45, logs["policy"].read_text()
        wait_for(lambda: log_has(logs["sim"], "episode 1 ended"), 120, "two episodes")
        assert stop(policy) == 0, logs["policy"].read_text()
        wait_sim_idle(env)  # the last step's messages went out a republish period ago
    finally:
        for proc in reversed(procs):
            stop(proc)
    assert rec.returncode == 0, logs["rec"].read_text()

    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        msgs = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    steps = [json.loads(m.data) for topic, m in msgs if topic == "/episode/step"]
    sent = [m.data for topic, m in msgs if topic == "/cmd_action"]
    images = {}
    for topic, m in msgs:
        if topic == "/camera/image_raw":
            images[stamp_ns(m.header)] = np.frombuffer(m.data, np.uint8).reshape(m.height, m.width)
    assert len(steps) >= 40, f"only {len(steps)} lock-step steps recorded"
    episodes = sorted({s["episode"] for s in steps})
    assert len(episodes) >= 2, "no episode ended: time_limit 25 should end several"
    # One command per step, never two for one observation (no double stepping across resets). The
    # policy waits for the recorder's cmd_vel subscription, but discovery matches each topic on its own:
    # its first few cmd_action messages can go out before its cmd_action publisher is matched with the
    # recorder (seen under load: 3 lost; the steps' actions are in episode/step). Such a lost prefix
    # is allowed, nothing else.
    acted = [s["action"] for s in steps]
    aligned = [d for d in range(6) if sent[: len(acted) - d] == acted[d:] and 0 <= len(sent) - (len(acted) - d) <= 1]
    assert aligned, f"{len(sent)} commands recorded for {len(acted)} steps, not one per step: {sent} vs {acted}"
    for e in episodes:
        idx = [s["step"] for s in steps if s["episode"] == e]
        assert idx == list(range(idx[0], idx[0] + len(idx))) and idx[-1] < 25
    # The node's actions are exactly the policy's greedy actions on the recorded frames. The camera is
    # best effort, so on loaded cores the recorder can miss a frame the policy got (the lock-step sim
    # re-sends it to the policy, not necessarily to the recorder): a step is replayed when its whole
    # frame stack was recorded, and nearly all must be.
    policy = Policy.from_checkpoint(pixel_policy)
    k = policy.spec.frame_stack
    replayed, greedy = [], []
    for e in episodes:
        ep = [s for s in steps if s["episode"] == e]
        frames = [images.get(s["obs_stamp_ns"]) for s in ep]
        for j, s in enumerate(ep):
            window = [frames[max(0, i)] for i in range(j - k + 1, j + 1)]  # the first frame repeated at the start
            if any(f is None for f in window):
                continue
            net_input = np.stack(window)[None] if k > 1 else window[0][None]
            replayed.append(int(policy.q_values(net_input).argmax()))
            greedy.append(s["action"])
    lost = sum(s["obs_stamp_ns"] not in images for s in steps)
    # (a few: 3 of 151 were lost once with a study and a suite loading both cores)
    assert lost <= max(2, len(steps) // 40) and len(replayed) >= len(steps) - k * lost, \
        f"{lost} of {len(steps)} frames not recorded"
    assert replayed == greedy


WATCH_STEPS = """
import sys, time, rclpy
from std_msgs.msg import String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("watch"); got = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: got.append(1), profile(topics.EPISODE_STEP))
end = time.monotonic() + 240
while len(got) < int(sys.argv[1]) and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(got))
"""


def test_bad_checkpoint_is_one_clear_line(tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"not a checkpoint")
    proc = start_node("policy_node", f"checkpoint:={bad}", env=ros_env(), log=tmp_path / "p.log")
    assert proc.wait(60) == 2
    log = (tmp_path / "p.log").read_text()
    assert str(bad) in log and "Traceback" not in log


def test_wrong_images_are_converted_or_dropped_and_the_node_survives(tmp_path, pixel_policy):
    import subprocess
    import sys

    from rosgraph import ROOT

    env = ros_env()
    log = tmp_path / "policy.log"
    policy = start_node("policy_node", f"checkpoint:={pixel_policy}", env=env, log=log)
    try:
        wait_for(lambda: log_has(log, "policy_node ready"), 60, "policy_node start")
        out = subprocess.run(
            [sys.executable, str(ROOT / "test" / "ros_client.py"), "images",
             "84:84:mono8", "168:168:rgb8", "100:50:mono8", "84:84:yuv422=drop", "64:64:bgr8", "84:84:mono8"],
            env=env, capture_output=True, text=True, timeout=90,
        )
        assert out.returncode == 0, out.stderr
        assert policy.poll() is None, "policy_node died on bad input"
    finally:
        stop(policy)
    results = {r["spec"]: r["actions"] for r in map(json.loads, out.stdout.splitlines())}
    assert len(results["84:84:mono8"]) == 1
    assert len(results["168:168:rgb8"]) == 1  # colour and 2x size: converted
    assert len(results["64:64:bgr8"]) == 1  # area-resized and converted
    assert len(results["100:50:mono8"]) == 1  # not square: centre-cropped (image_fit's default), issue 14
    assert results["84:84:yuv422"] == []  # unknown encoding: dropped
    text = log.read_text()
    assert "dropping camera image" in text and "unsupported image encoding" in text  # later drops: rate-limited
    assert text.count("dropping camera image") == 1


@pytest.mark.parametrize("mode", ["pixels", "state"])
def test_hostile_input_is_dropped_and_the_node_keeps_driving(tmp_path, mode, pixel_policy, state_policy):
    """Malformed records, a hostile track description, absurd or backward stamps, non-finite odometry
    and an oversized frame: none produces a command or kills the node, and after each one a
    well-formed observation gets exactly one command. A client that subscribes cmd_vel alone."""
    import subprocess
    import sys

    from rosgraph import ROOT

    env = ros_env()
    log = tmp_path / "policy.log"
    checkpoint = pixel_policy if mode == "pixels" else state_policy
    policy = start_node("policy_node", f"checkpoint:={checkpoint}", env=env, log=log)
    try:
        wait_for(lambda: log_has(log, "policy_node ready"), 60, "policy_node start")
        out = subprocess.run([sys.executable, str(ROOT / "test" / "ros_client.py"), "hostile", mode],
                             env=env, capture_output=True, text=True, timeout=180)
        assert out.returncode == 0, out.stderr
        assert policy.poll() is None, "policy_node died on hostile input:\n" + log.read_text()
    finally:
        stop(policy)
    cases = [json.loads(line) for line in out.stdout.splitlines()]
    assert len(cases) >= 14, out.stdout
    for case in cases:
        want = 1 if case["case"] in ("probe", "stamp back to 1 s (a restarted sim)") else 0  # ros_client.ANSWERED
        if case["case"] == "stamp 2^31-1 s":
            want = 0  # more than an hour ahead of the newest stamp: refused
        assert len(case["actions"]) == want, (case, log.read_text()[-3000:])
    text = log.read_text()
    assert "Traceback" not in text
    assert "ignoring an episode/step message" in text and "a new stream" in text
    if mode == "state":  # issue 24 item 6: hostile descriptions killed a state policy_node (warnings are rate-limited)
        assert "cannot use track/description" in text and "dropping odometry" in text


@pytest.mark.parametrize("case", ["track straight_length of 400 digits", "track obstacle yaw of 400 digits"])
def test_a_state_policy_started_after_a_hostile_latched_description_waits_for_a_good_one(tmp_path, state_policy, case):
    """Issue 24 item 6: a latched track/description with a 400-digit number killed every state policy_node
    started after it. Now it says so in one line, keeps waiting, and drives on the next good description."""
    import subprocess
    import sys

    from rosgraph import ROOT

    env = ros_env()
    log = tmp_path / "policy.log"
    client = subprocess.Popen([sys.executable, str(ROOT / "test" / "ros_client.py"), "latched", case], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    policy = None
    try:
        assert json.loads(client.stdout.readline()) == {"latched": case}
        policy = start_node("policy_node", f"checkpoint:={state_policy}", env=env, log=log)
        out, err = client.communicate(timeout=180)
        assert client.returncode == 0, err
        assert policy.poll() is None, "policy_node died on the latched description:\n" + log.read_text()
    finally:
        if client.poll() is None:
            client.kill()
        if policy is not None:
            stop(policy)
    results = {c["case"]: c["actions"] for c in map(json.loads, out.splitlines())}
    assert results == {"odom while only the hostile track is known": [], "good track": [],
                       "probe": results["probe"]} and len(results["probe"]) == 1, results
    text = log.read_text()
    assert "Traceback" not in text and "(still waiting for a usable one)" in text, text
