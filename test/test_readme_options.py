"""Options the README documents, each run the way a user runs it: ``make demo``'s command on the bundled
bag, ``policy_node sample:=true``, teleop's space-to-brake, ``nac-train --topic-*`` on a bag recorded
under other names, ``--preset paper`` and ``--device auto`` (parsed and configured)."""
import json
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader, Writer
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags.demos import DemoConfig, record_demonstrations
from nac_ros.bags.reader import read_bags
from rosgraph import ROOT, log_has, ros_env, start_node, stop, tmux, wait_for
from sim import actions

TS = get_typestore(Stores.ROS2_JAZZY)


def makefile_recipe(target: str) -> list[str]:
    """The command lines of a Makefile target, as `make` would run them (variables expanded)."""
    text = (ROOT / "Makefile").read_text()
    variables = dict(re.findall(r"^([A-Z_]+)\s*:?=\s*(.*)$", text, re.M))
    lines = re.search(rf"^{target}:.*\n((?:\t.*\n)+)", text, re.M).group(1).splitlines()

    def expand(s: str) -> str:
        while (m := re.search(r"\$\(([A-Z_]+)\)", s)) is not None:
            s = s[: m.start()] + variables[m.group(1)] + s[m.end():]
        return s

    return [expand(line.strip()) for line in lines]


def test_make_demo_command_trains_on_the_bundled_bag(tmp_path):
    """`make demo` (README "Set-up"): its nac-train command, exactly as the Makefile has it, on
    bags/demo_mixed, with a shortened budget and --out in a temporary folder; what it writes is what
    the README lists, and the demonstrations' mean return is the README's 159."""
    recipe = makefile_recipe("demo")
    train = [shlex.split(line) for line in recipe if "nac-train" in line]
    assert len(train) == 1, recipe
    argv = train[0]
    assert argv[0] == ".venv/bin/nac-train" and argv[argv.index("--bag") + 1] == "bags/demo_mixed"
    assert argv[argv.index("--preset") + 1] == "quick" and argv[argv.index("--obs") + 1] == "state"
    out = tmp_path / "demo"
    argv[argv.index("--out") + 1] = str(out)
    argv[0] = str(Path(sys.executable).with_name("nac-train"))  # the venv's console script
    proc = subprocess.run([*argv, "--pretrain-steps", "300", "--online-steps", "100", "--eval-interval", "100",
                           "--eval-episodes", "2", "--no-progress"], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    for name in ("learning_curve.png", "results.json", "policy.pt", "config.json", "metrics.csv", "command.json"):
        assert (out / name).is_file(), name
    assert list(out.rglob("events.out.tfevents.*")), "no TensorBoard logs"
    results = json.loads((out / "results.json").read_text())
    assert results["method"] == "nac" and results["obs"] == "state" and results["seed"] == 0
    assert round(results["demonstrations"]["mean_return"]) == 159  # README: "against the demonstrations' 159"
    assert np.isfinite(results["final_eval"]["mean_return"]) and results["final_eval"]["episodes"] == 2
    # the quick preset's budget the README states: 5000 updates on the demos, then 20 000 environment steps
    # in 2 environment processes, 20 greedy episodes per evaluation every 2500
    from nac_ros.learning.config import train_preset
    quick = train_preset("quick", "state", "nac")
    assert (quick.pretrain_updates, quick.online_steps, quick.num_envs) == (5000, 20_000, 2)
    assert (quick.eval_episodes, quick.eval_interval) == (20, 2500)
    readme = (ROOT / "README.md").read_text()
    assert "5000 updates on the demos, then\n20 000 environment steps" in readme
    assert (out / "learning_curve.png").stat().st_size > 10_000


def test_preset_paper_and_device_auto_are_parsed_and_configured():
    """--preset paper: the paper's hyperparameters (Nature CNN on 4 frames, 1M replay, T = 10k, batch 32,
    100k updates on the demos); --device auto: CUDA when torch sees one, else the CPU."""
    import torch

    from nac_ros.cli import train as cli

    args = cli.build_parser().parse_args(["--bag", "b", "--out", "o", "--preset", "paper", "--device", "auto"])
    cfg = cli.new_config(args, "nac")
    assert (cfg.network, cfg.frame_stack, cfg.replay_capacity, cfg.target_update_interval, cfg.batch_size) == \
        ("cnn", 4, 1_000_000, 10_000, 32)
    assert cfg.pretrain_updates == 100_000 and cfg.gamma == 0.99
    assert cfg.device == ("cuda" if torch.cuda.is_available() else "cpu")
    quick = cli.new_config(cli.build_parser().parse_args(["--bag", "b", "--out", "o"]), "nac")
    assert quick.replay_capacity < cfg.replay_capacity  # the default preset is not the paper's
    cpu = cli.new_config(cli.build_parser().parse_args(["--bag", "b", "--out", "o", "--device", "cpu"]), "nac")
    assert cpu.device == "cpu"


def rename_topics(src: Path, dst: Path, mapping: dict[str, str]) -> None:
    """A copy of bag ``src`` with its topics renamed (a bag recorded under other names)."""
    with Reader(src) as reader, Writer(dst, version=9) as writer:
        conns = {}
        for c in reader.connections:
            conns[c.id] = writer.add_connection(mapping.get(c.topic, c.topic), c.msgtype, typestore=TS,
                                                offered_qos_profiles=c.ext.offered_qos_profiles)
        for c, t, raw in reader.messages():
            writer.write(conns[c.id], t, raw)


def test_train_topic_options_read_a_bag_recorded_under_other_names(tmp_path):
    bag = tmp_path / "bag"
    record_demonstrations(bag, DemoConfig(transitions=80, corrupt=(0.0,), seed=2, time_limit=40), progress=False)
    mapping = {"/odom": "/robot/odom", "/cmd_vel": "/robot/cmd_vel", "/cmd_action": "/robot/cmd_action",
               "/reward": "/robot/reward", "/episode/step": "/robot/episode/step",
               "/track/description": "/robot/track", "/camera/image_raw": "/robot/front/image"}
    renamed = tmp_path / "renamed"
    rename_topics(bag, renamed, mapping)
    base = [sys.executable, "-m", "nac_ros.cli.train", "--bag", str(renamed), "--obs", "state", "--pretrain-steps",
            "20", "--online-steps", "0", "--eval-episodes", "1", "--no-progress"]
    without = subprocess.run([*base, "--out", str(tmp_path / "no")], cwd=ROOT, capture_output=True, text=True,
                             timeout=300)
    assert without.returncode == 2 and "missing" in without.stderr, without.stderr[-2000:]
    flags = ["--topic-odom", "/robot/odom", "--topic-cmd-vel", "/robot/cmd_vel", "--topic-cmd-action",
             "/robot/cmd_action", "--topic-reward", "/robot/reward", "--topic-episode-step", "/robot/episode/step",
             "--topic-track", "/robot/track", "--topic-image", "/robot/front/image"]
    run = tmp_path / "run"
    proc = subprocess.run([*base, *flags, "--out", str(run)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    original = read_bags([bag], obs="state")  # the bag under its own names, read as nac-train reads it
    a = json.loads((run / "results.json").read_text())["demonstrations"]
    assert (a["episodes"], a["transitions"]) == (len(original.returns), original.transitions)
    assert a["mean_return"] == pytest.approx(float(np.mean(original.returns)))
    assert a["transitions"] >= 40  # the same data, read under the other names


WATCH_STEPS = """
import json, sys, time, rclpy
from std_msgs.msg import String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("watch"); got = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: got.append(m.data), profile(topics.EPISODE_STEP))
end = time.monotonic() + 120
while len(got) < int(sys.argv[1]) and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(len(got))
"""


def drive_and_record(tmp_path: Path, checkpoint: Path, sample: str, n_steps: int = 40) -> Path:
    """recorder_node, the lock-step sim and policy_node (sample:=...) until ``n_steps`` steps went by."""
    env = ros_env()
    bag = tmp_path / f"bag-{sample}"
    logs = {n: tmp_path / f"{n}-{sample}.log" for n in ("rec", "sim", "policy")}
    rec = start_node("recorder_node", f"output:={bag}", env=env, log=logs["rec"])
    procs = [rec]
    try:
        wait_for(lambda: log_has(logs["rec"], "recording"), 30, "recorder start")
        procs.append(start_node("sim_node", "mode:=lockstep", "seed:=4", "time_limit:=100", env=env, log=logs["sim"]))
        wait_for(lambda: log_has(logs["rec"], "first message on /odom"), 60, "the sim's first odometry")
        watch = subprocess.Popen([sys.executable, "-c", WATCH_STEPS, str(n_steps)], env=env, stdout=subprocess.PIPE,
                                 text=True)
        procs.append(start_node("policy_node", f"checkpoint:={checkpoint}", f"sample:={sample}", "seed:=3", env=env,
                                log=logs["policy"]))
        seen, _ = watch.communicate(timeout=180)
        assert int(seen) >= n_steps, logs["policy"].read_text()
    finally:
        for proc in reversed(procs):
            stop(proc)
    assert rec.returncode == 0, logs["rec"].read_text()
    return bag


def test_policy_node_sample_true_samples_pi_q(tmp_path, state_policy):
    """sample:=false acts greedily (every recorded action is argmax Q of its recorded observation);
    sample:=true draws from π_Q = softmax(Q/α): many actions are not the greedy one."""
    from nac_ros.bags.reader import read_bags
    from nac_ros.learning.policy import Policy

    greedy = Policy.from_checkpoint(state_policy)

    def disagreements(bag: Path) -> tuple[int, int]:
        data = read_bags([bag], obs="state")
        pairs = [(greedy.act(ep.observations[i]), int(ep.actions[i])) for ep in data.episodes for i in range(len(ep))]
        return sum(a != b for a, b in pairs), len(pairs)

    off, n = disagreements(drive_and_record(tmp_path, state_policy, "false"))
    assert n >= 30 and off == 0, (off, n)
    off, n = disagreements(drive_and_record(tmp_path, state_policy, "true"))
    assert n >= 30 and off >= n // 5, (off, n)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed (.ci/run installs it)")
def test_teleop_space_brakes(tmp_path):
    """teleop_node (README): space brakes. After a few accelerate ticks, space sends the brake action and
    the set-point goes down by SPEED_STEP per tick."""
    env = ros_env()
    bag = tmp_path / "cmds"
    rec_log = tmp_path / "rec.log"
    rec = start_node("recorder_node", f"output:={bag}", "topics:=[cmd_vel,cmd_action]", "use_sim_time:=false",
                     env=env, log=rec_log)
    session = f"teleop_brake{env['ROS_DOMAIN_ID']}_{int(time.time())}"
    exports = " ".join(f"{k}={shlex.quote(env[k])}" for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "PATH"))
    cmd = f"env {exports} {shlex.quote(sys.executable)} -m nac_ros.nodes.teleop_node --ros-args -p key_timeout:=0.6"
    try:
        wait_for(lambda: log_has(rec_log, "subscribed /cmd_action"), 30, "recorder")
        tmux("new-session", "-d", "-s", session, "-x", "160", "-y", "10", "-c", str(ROOT), cmd)
        wait_for(lambda: "set-point" in tmux("capture-pane", "-p", "-t", session), 60, "teleop status line")

        def press_until(key: str, reached, what: str) -> None:
            def pressed():  # a terminal repeats a held key; here one key press per poll until it shows
                tmux("send-keys", "-t", session, key)
                shown = re.findall(r"set-point\s+([0-9.]+) m/s", tmux("capture-pane", "-p", "-t", session))
                return shown and reached(float(shown[-1]))
            wait_for(pressed, 30, what, interval=0.25)

        # "at least": the set-point climbs 0.5 m/s a tick (5 Hz) while w is held, so any one value is on the
        # screen for 0.2 s only, and a poll on a loaded machine missed exactly 1.5 (2 of 2 full-suite runs)
        press_until("w", lambda v: v >= 1.5, "accelerate to at least 1.5 m/s")
        press_until("Space", lambda v: v == 0.0, "brake to 0 m/s with space")
        tmux("send-keys", "-t", session, "q")
        wait_for(lambda: session not in subprocess.run(["tmux", "ls"], capture_output=True, text=True).stdout, 15,
                 "teleop exit")
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)
        stop(rec, signal.SIGINT)
    with AnyReader([bag], default_typestore=TS) as reader:
        msgs = [(c.topic, reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()]
    seq = [m.data for topic, m in msgs if topic == "/cmd_action"]
    speeds = [m.linear.x for topic, m in msgs if topic == "/cmd_vel"]
    brake = actions.action_index(1, 2)
    assert brake in seq, seq
    first = seq.index(brake)
    assert max(speeds[:first]) >= 1.5 - 1e-9
    # each brake tick lowers the set-point by SPEED_STEP until 0
    i = speeds.index(max(speeds[:first]))
    assert speeds[first] == pytest.approx(max(speeds[first - 1], 0.0) - actions.SPEED_STEP, abs=1e-9) or \
        speeds[first] == 0.0
    assert min(speeds[first:]) == 0.0 and i < first
